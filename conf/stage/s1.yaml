# Stage 1 (paper Eq. 3, L_S1): semi-supervised pre-training on hand-only and object-only sources;
# no phi or mask-projection terms.
name: s1
number: 1
init_from: null  # a checkpoint to start from, or null (ImageNet weights if model.pretrained)
