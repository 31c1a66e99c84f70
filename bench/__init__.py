"""Benchmarks (scripts printing JSON figures) and the code only they and the tests use:
synthetic two-view problems (``bench.synthetic``), the vectorised 2-D formation simulator
(``bench.sim2d``) and the PCA-basis training script (``bench.train_pca``). Nothing in the
five runtime packages imports it (checked by import-linter in ``make test``)."""
