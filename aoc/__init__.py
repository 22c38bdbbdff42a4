"""The command-line tools and the application layer: config composition, the DAG runner's entry
point, the group classifier, the threshold-sweep summary, the report page, the results tables."""
