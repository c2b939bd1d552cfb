"""Train DGCM-Net from a config file: ``python train.py --config C --workdir W``
(:mod:`dgcmjax.commands.train`)."""

if __name__ == "__main__":
    from dgcmjax.commands.train import main

    raise SystemExit(main())
