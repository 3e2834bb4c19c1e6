# Stage 2 (paper Eq. 4, L_S2 = L_S1 + phi + mask projection): starts from a stage-1 checkpoint,
# given by path or "latest" (the newest stage-1 run's last.ckpt).
name: s2
number: 2
init_from: latest
