# The stability-driven sampler (paper Sec. 3.2) at the paper's settings: K = 30 iterations of
# N = 300 samples, T = 120 steps, 20 hinge DoFs. backend: mujoco (MuJoCo C on CPU threads),
# warp (mujoco-warp; device cuda or cpu) or auto (warp on CUDA where there is a GPU, else mujoco).
iterations: 30
samples: 300
steps: 120
dof: 20
seed: 0
objective: stability   # or displacement
without: []            # cost terms switched off
links: ellipsoid       # or mesh (hand links as mesh segments)
object: mesh           # the reference mesh (hull if convex, convex decomposition if not), hull, decompose or ellipsoid
backend: auto
device: null
threads: null
batch_scenes: 64
