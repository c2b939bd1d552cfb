"""Train DGCM-Net from a config file.

    python train.py --config configs/train/smoke.py --workdir runs/smoke [--config.<field>=<value>]

Generates the config's dataset first when it is absent; resumes from the workdir's latest
checkpoint when there is one. Runs under jemalloc when it is installed (dgcmjax/allocator.py).
See dgcmjax/trainer.py.
"""

if __name__ == "__main__":
    from dgcmjax import allocator

    allocator.exec_with_jemalloc()  # before JAX is imported: see dgcmjax/allocator.py

    from dgcmjax.trainer import main

    raise SystemExit(main())
