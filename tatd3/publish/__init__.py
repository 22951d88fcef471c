"""Publishing into ``experiments/results/``: finished runs (:mod:`tatd3.publish.runs`), their
tables and figures (:mod:`tatd3.publish.tables`), a study (:mod:`tatd3.publish.study`), and a
study's storage rebuilt from its published table (:mod:`tatd3.publish.restore`). The verbs
``tatd3 publish``, ``tatd3 publish-study`` and ``tatd3 restore-study`` run them."""
