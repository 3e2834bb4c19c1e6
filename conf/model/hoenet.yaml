# The front-end network (paper Sec. 3.1): ResNet18 encoder-decoder, pixel heads, parameter head.
heatmap_size: 64
pretrained: null    # a local torchvision resnet18 state_dict file (nothing is downloaded)
decoder_channels: [256, 128, 64]
head_hidden: 512
dropout: 0.0
joint_regressor:
  path: ${paths.data_dir}/joint_regressor.pt   # fitted on first use when missing
  steps: 500
  batch: 256
  lr: 1.0e-3
