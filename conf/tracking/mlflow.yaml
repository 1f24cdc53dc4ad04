# MLflow in a local SQLite database (MLflow 3 has no file store) with artifacts in a folder beside it.
# Open the UI: mlflow ui --backend-store-uri sqlite:///<output_dir>/mlflow.db
enabled: true
uri: sqlite:///${paths.output_dir}/mlflow.db
artifact_dir: ${paths.output_dir}/mlartifacts
experiment: hmt
run_name: null
parent_run_id: null
log_checkpoint: true
tags: {}
