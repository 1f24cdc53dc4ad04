# The training loop (schema: hmt_core.config.schema.TrainerConf).
epochs: null              # null: the schedule's (experiment=paper_schedule), else the model's, else 10
batch_size: 32            # samples per step: frames, or windows of a recurrent servant (batch_size // segment_len segments)
eval_batch_size: 64       # the same for held-out evaluation (with eval_segment_len)
segment_len: 16           # recurrent servants: consecutive windows per training item
eval_segment_len: 64
zone_margin: 0            # servants: also train on this many frames either side of each run of their zone (the
                          # transitions the MCN may hand them early or late); validation and test stay on the zone
label_lead: 0             # servants: learn the steering recorded this many frames after the input frame (a driver
                          # steers a little late; with 0, the recorded lag is learned and driven); training,
                          # validation, the low-pass fit and the test MSE all use that target (docs/training.md)
target: steering          # servants' label: steering (what the driver recorded, the paper's) | expert (the simulator's
                          # noise-free expert at each frame's pose, hmt-frames `expert_steering`: no noise, drift or
                          # lag, so label_lead does not shift it; sim laps only)
val_target: null          # the label of the validation figure (the kept epoch, early stopping, smoothing=auto's fit):
                          # null: target's; expert: choose against the noise-free expert whatever the training label
ema_epochs: 0             # >0: validation, early stopping and the checkpoint use an exponential moving average of
                          # the weights over about this many epochs (hmt_core.train.optim.WeightAverage); 0: the raw weights
optimizer:
  name: adam              # adam | adamw | sgd | rmsprop
  lr: 1.0e-3
  weight_decay: 0.0
  momentum: 0.9
  betas: [0.9, 0.999]
  eps: 1.0e-8
scheduler:
  name: none              # none | step | exponential | cosine | plateau
  step_size: 30
  gamma: 0.1
  patience: 5
  min_lr: 0.0
  warmup_epochs: 0
early_stopping:
  patience: 20            # epochs without improvement of monitor; null disables
  min_delta: 0.0
  monitor: val_loss       # any per-epoch metric: val_loss, val_mse, val_accuracy (mode: max)
  mode: min
augment:                  # training batches only (hmt_core/train/augment.py)
  mirror: 0.0             # probability an item is mirrored: views flipped and swapped, steering negated
  brightness: 0.0         # relative brightness jitter per item
  erase: 0.0              # probability an item has one random rectangle painted its mean colour
init_from:                # start from a trained checkpoint's layers, not random weights (fine-tune a model on
                          # new laps, e.g. the car's own; or a stem learned by the MCN): null: random
  checkpoint: null        # a model checkpoint (.safetensors)
  layers: null            # {this model's layer: the checkpoint's} (a layer's `name`, else op and index: conv2d1);
                          # null: every layer whose name and weight shapes match
  freeze: []              # copied layers that stay fixed while the rest trains
distill:                  # classifiers: also learn a trained teacher's softened probabilities (knowledge distillation)
  teacher: null           # a classifier checkpoint with the same tasks (e.g. the paper MCN for the lean one); null: off
  weight: 0.5             # loss = (1 - weight) * cross-entropy + weight * T^2 * KL(teacher || student), both at T
  temperature: 2.0        # T
grad_clip: null           # max total gradient norm before each optimizer step; null: no clipping
device: auto              # auto | cpu | cuda | cuda:N
num_threads: null         # torch CPU threads; null: torch's default (OMP_NUM_THREADS), cores / processes with DDP
num_workers: 0
nproc: 1                  # >1: that many local data-parallel processes (torch.distributed)
backend: auto             # auto (gloo on CPU, nccl on GPU) | gloo | nccl
deterministic: true
max_minutes: null         # wall-clock guard: stop training after this many minutes; null: no limit
resume: null              # path of a run's checkpoints/last.state.safetensors
save_every: 1
progress: true
limit_batches: null
smoothing: null           # servants' steering low-pass (hmt_core.models.dispatcher.low_pass): null keeps the model config's
                          # `smoothing`; auto fits it on the validation laps (0 when it does not help); or a number in [0, 1)
