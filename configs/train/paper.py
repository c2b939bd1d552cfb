"""The paper's training: full DGCM-Net at 128 px on the paper's data (configs/data/paper.py).

Adam, lr 1e-4 divided by 10 every 5 epochs, 35 epochs, 25 positive + 25 negative pairs a batch.
An "epoch" here is one pass over the ~166k training views as anchors: 166,100 / 50 steps.
"""

import ml_collections

STEPS_PER_EPOCH = 166_100 // 50


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data = ml_collections.ConfigDict()
    c.data.config = "configs/data/paper.py"  # relative to the repository
    c.data.overrides = ()  # e.g. ("--config.poses_per_object=100",)
    c.data.dir = "data/paper"  # relative to the repository; "" = <workdir>/data
    c.model = ml_collections.ConfigDict()
    c.model.crop_size = 128
    c.model.width = 1.0
    c.model.resnet_blocks = (3, 4)  # ResNet-50's conv2_x, conv3_x
    c.model.descriptor_dim = 256
    c.model.decoder_features = (256, 128, 64, 64, 32)
    # A local .npz of torchvision ResNet-50 weights (python -m dgcmjax.commands.convert_imagenet);
    # "" = random.
    c.imagenet_weights = ""
    # "float32" or "bfloat16": the dtype convolutions and matmuls run in (activations too);
    # parameters, optimizer state, batch-norm statistics, losses and exported models stay float32.
    c.compute_dtype = "float32"
    c.batch_positive = 25
    c.batch_negative = 25
    c.lr = 1e-4
    c.lr_decay_factor = 10.0
    c.lr_decay_steps = 5 * STEPS_PER_EPOCH
    c.steps = 35 * STEPS_PER_EPOCH
    c.occlusion_max = 0.25  # online augmentation (Table 1)
    c.noise_sigma = 0.01
    c.holdout_per_class = 1  # instances per class kept out of training for evaluation
    c.retrieval_views = 512  # held-out views in the retrieval-accuracy gallery
    c.eval_batches = 4
    c.log_every = 50
    c.eval_every = 2000
    c.checkpoint_every = 2000
    c.keep_checkpoints = 3
    # Pair batches are made ahead in one thread (0) or in this many worker processes; batch k is
    # the same either way, so this may change on resume.
    c.loader_workers = 0
    # Where pairs are made: "device" (views decoded once onto the devices, batches built inside
    # the jitted step), "host" (numpy, dgcmjax.training.batches, in the loader above), or "auto":
    # "device" when a device's share of the views fits device_dataset_bytes, else "host".
    c.input_pipeline = "auto"
    c.device_dataset_bytes = 16 * 2**30  # bytes of views a device may hold (device pipeline)
    return c
