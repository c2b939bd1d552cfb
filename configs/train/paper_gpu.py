"""The paper's network on one accelerator, for scripts/accelerator_run.sh (minutes, not epochs).

Departures from configs/train/paper.py, all for the accelerator: convolutions and matmuls in
bfloat16 (parameters, optimizer state, batch-norm statistics and losses stay float32); a batch
four times the paper's (100 + 100 pairs, so a step has enough work for the device) with the
learning rate scaled linearly (1e-4 -> 4e-4, decayed as the paper's but by steps of this batch);
pairs made on the device (the paper's 151k training views at 128 px take 12.4 GB: the budget is
raised to 40 GiB, half an H100); held-out evaluation and checkpoints every 500 steps.

    bash scripts/accelerator_run.sh OUT        (on the accelerator: data, bench, training, export)
    python train.py --config configs/train/paper_gpu.py --workdir runs/paper_gpu   (training alone)
"""

import ml_collections

from configs.train import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.data.dir = ""  # a directory; "" = <workdir>/data
    c.compute_dtype = "bfloat16"  # the dtype of convolutions and matmuls
    c.batch_positive = 100  # positive pairs a step
    c.batch_negative = 100  # negative pairs a step
    c.lr = 4e-4  # Adam's learning rate at step 0; linear scaling: 4x the paper's batch
    c.lr_decay_steps = paper.STEPS_PER_EPOCH * 5 // 4  # steps: 5 epochs of this batch
    c.steps = paper.STEPS_PER_EPOCH * 35 // 4  # steps: 35 epochs of this batch
    c.loader_workers = 8  # worker processes of the host pipeline, where it is asked for
    c.input_pipeline = "device"  # pairs made inside the jitted step
    c.device_dataset_bytes = 40 * 2**30  # bytes of views a device may hold: 40 GiB
    c.log_every = 25  # steps between metrics.jsonl rows
    c.eval_every = 500  # steps between held-out evaluations
    c.checkpoint_every = 500  # steps between checkpoints
    return c
