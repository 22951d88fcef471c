"""``tatd3 restore-study``, as a script: a study's storage rebuilt from its published
``trials.csv`` (:mod:`tatd3.publish.restore`)."""

import sys

from tatd3.publish.restore import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
