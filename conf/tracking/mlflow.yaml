# MLflow tracking (tatd3/config.py, TrackingConfig): into $MLFLOW_TRACKING_URI when it is set,
# as MLflow's own client does, else sqlite:///mlflow.db in the working directory.
# tracking.uri=http://host:5000 for a shared server.
uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///mlflow.db}
