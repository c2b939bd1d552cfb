"""Train DGCM-Net from a config file.

    python train.py --config configs/train/smoke.py --workdir runs/smoke [--config.<field>=<value>]

Generates the config's dataset first when it is absent; resumes from the workdir's latest
checkpoint when there is one. See dgcmjax/trainer.py.
"""

from dgcmjax.trainer import main

if __name__ == "__main__":
    raise SystemExit(main())
