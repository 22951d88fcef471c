enabled: true
uri: sqlite:///mlflow.db    # or http://host:5000 for a shared MLflow server
experiment: tatd3
video: true
run_name: null
