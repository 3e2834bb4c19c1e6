# Stage 2 (paper Eq. 4, L_S2 = L_S1 + phi + mask projection): starts from a stage-1 checkpoint,
# given by path or "latest" (the last.ckpt of the stage-1 run that finished last).
name: s2
number: 2
init_from: latest
