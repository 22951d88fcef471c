"""tatd3: Twin Actor TD3 on BipedalWalker, with Hydra configs, MLflow tracking and Optuna sweeps."""

__version__ = "0.1.0"
