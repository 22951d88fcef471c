"""``tatd3 publish``, as a script: publish runs into ``experiments/results/``, print its tables,
draw its figures (:mod:`tatd3.publish.cli`; ``--help`` lists the commands)."""

import sys

from tatd3.publish.cli import main

if __name__ == "__main__":
    main(sys.argv[1:])
