# No MLflow logging (checkpoints and plots are still written to the run folder).
defaults:
  - mlflow
enabled: false
