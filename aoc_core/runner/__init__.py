"""The runner: the DAG, cache keys from the code, the config schema, sharding and worker pools."""
