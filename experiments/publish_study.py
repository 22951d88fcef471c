"""``tatd3 publish-study``, as a script: an Optuna study and its MLflow runs into
``experiments/results/<study>/`` (:mod:`tatd3.publish.study`)."""

import sys

from tatd3.publish.study import main

if __name__ == "__main__":
    main(sys.argv[1:])
