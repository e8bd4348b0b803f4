"""Scale-out on Ray: generation and ingest cut into units that are pure functions of their inputs.

Workers (Ray actors) compute; the driver alone writes shards and commits the manifest, so the
store's crash-safety and resume rules hold unchanged on a cluster. Ray is imported lazily.
"""
