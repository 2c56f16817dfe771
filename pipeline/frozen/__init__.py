"""A finished dataset as its readers see it: shards, manifests, splits tables and the A* that checks the
paths in them. With :mod:`pipeline.base`, the only part of the pipeline that ``hmp`` may import."""
