"""The floor every other stands on: errors, the environment's switches, atomic files, settings tables,
parallel backends and image files. Nothing here imports another floor of the pipeline."""
