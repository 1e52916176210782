"""Entry point kept for `python -m opformer_mf.estimator.train` and `torchrun -m ...`: see `opformer-mf train`."""

if __name__ == "__main__":
    from opformer_mf.estimator.training.loop import main

    raise SystemExit(main())
