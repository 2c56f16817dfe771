"""The run machinery: the stage runner, its ledger, atomic files, parallel backends and settings tables."""
