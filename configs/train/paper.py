"""The paper's training: full DGCM-Net at 128 px on the paper's data (configs/data/paper.py).

Adam, lr 1e-4 divided by 10 every 5 epochs, 35 epochs, 25 positive + 25 negative pairs a batch.
An "epoch" here is one pass over the ~166k training views as anchors: 166,100 / 50 steps.

    python train.py --config configs/train/paper.py --workdir runs/paper
"""

import ml_collections

STEPS_PER_EPOCH = 166_100 // 50


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0  # integer; initialisation, pair choice and augmentation derive from it
    c.data = ml_collections.ConfigDict()  # the dataset, generated first when absent
    c.data.config = "configs/data/paper.py"  # a data config path, relative to the repository
    c.data.overrides = ()  # --config.<field>=<value> strings: ("--config.poses_per_object=100",)
    c.data.dir = "data/paper"  # a directory, relative to the repository; "" = <workdir>/data
    c.model = ml_collections.ConfigDict()  # the network's shape (dgcmjax.network.config)
    c.model.crop_size = 128  # pixels: the input's side, a multiple of 32
    c.model.width = 1.0  # channel multiplier (1.0 = the paper's network)
    c.model.resnet_blocks = (3, 4)  # bottlenecks in ResNet-50's conv2_x, conv3_x
    c.model.descriptor_dim = 256  # values in the descriptors f and c
    c.model.decoder_features = (256, 128, 64, 64, 32)  # channels of each decoder block (x width)
    # A local .npz of torchvision ResNet-50 weights (python -m dgcmjax.commands.convert_imagenet);
    # "" = random.
    c.imagenet_weights = ""
    # "float32" or "bfloat16": the dtype convolutions and matmuls run in (activations too);
    # parameters, optimizer state, batch-norm statistics, losses and exported models stay float32.
    c.compute_dtype = "float32"
    c.batch_positive = 25  # positive pairs a step (the whole batch, over every device)
    c.batch_negative = 25  # negative pairs a step
    c.lr = 1e-4  # Adam's learning rate at step 0
    c.lr_decay_factor = 10.0  # the learning rate is divided by this every lr_decay_steps
    c.lr_decay_steps = 5 * STEPS_PER_EPOCH  # steps
    c.steps = 35 * STEPS_PER_EPOCH  # steps in all
    c.occlusion_max = 0.25  # fraction of an image's object pixels occluded, U(0, max) (Table 1)
    c.noise_sigma = 0.01  # Gaussian noise's sigma on the normals and VD-NOC inputs (their units)
    c.holdout_per_class = 1  # instances per class kept out of training for evaluation
    c.retrieval_views = 512  # held-out views in the retrieval-accuracy gallery
    c.eval_batches = 4  # held-out pair batches the VD-NOC error and distances average over
    c.log_every = 50  # steps between metrics.jsonl rows
    c.eval_every = 2000  # steps between held-out evaluations
    c.checkpoint_every = 2000  # steps between checkpoints
    c.keep_checkpoints = 3  # checkpoints kept (the newest)
    # Pair batches are made ahead in one thread (0) or in this many worker processes; batch k is
    # the same either way, so this may change on resume.
    c.loader_workers = 0
    # Where pairs are made: "device" (views decoded once onto the devices, batches built inside
    # the jitted step), "host" (numpy, dgcmjax.training.batches, in the loader above), or "auto":
    # "device" wherever each device's share holds two objects a window, else "host".
    c.input_pipeline = "auto"
    c.device_dataset_bytes = 16 * 2**30  # bytes of views a device may hold (device pipeline)
    # Over that budget the views go on the device in windows of objects, the next prefetched;
    # steps trained on one window before the next (dgcmjax.training.device_pipeline.ViewPlan).
    c.window_steps = 1000
    # Batch norm's statistics in training: "global", of the whole batch over every device (one
    # all-reduce a batch-norm layer, forward and backward; any device count trains alike), or
    # "device", of each device's rows (the gradients, statistics and metrics averaged once a
    # step, as pmap training without synchronised batch norm; the run depends on the device
    # count). Across processes, where each all-reduce is a network round trip, "device" is the
    # faster one.
    c.batch_norm_stats = "global"
    return c
