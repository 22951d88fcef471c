# MLflow tracking, by default into sqlite:///mlflow.db in the working directory
# (tatd3/config.py, TrackingConfig). tracking.uri=http://host:5000 for a shared server.
