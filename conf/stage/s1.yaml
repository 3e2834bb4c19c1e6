# Stage 1 (paper Eq. 4): semi-supervised pre-training on hand-only and object-only sources.
name: s1
number: 1
