"""The dataset on disk: Parquet + MCAP shards of whole episodes and one JSON manifest.

Writers commit shard by shard (temporary name, fsync, rename, manifest replaced atomically), so a
crash or kill leaves every committed episode readable and the run resumable.
"""
