"""Entry point kept for `python -m opformer_mf.estimator.train_data`: see `opformer-mf train-data`."""

if __name__ == "__main__":
    from opformer_mf.estimator.training.data import main

    raise SystemExit(main())
