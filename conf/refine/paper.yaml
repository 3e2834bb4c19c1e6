# The stability-driven refinement (paper Sec. 3.2) at the paper's settings: K = 30 iterations of
# N = 300 samples, T = 120 steps, 20 hinge DoFs. Every key is a field of
# hoe_train.refine.config.RefineConfig, with its default (tests/test_refine_config.py checks
# that they agree). backend: mujoco (MuJoCo C on CPU threads), warp (mujoco-warp; device cuda
# or cpu) or auto (warp on CUDA where there is a GPU, else mujoco). workers / devices spread the
# scenes over processes / GPUs as hoe-refine's --workers / --devices do.
iterations: 30
samples: 300
steps: 120
dof: 20
seed: 0
stop_patience: null   # convergence stop (off): end once no best cost fell by stop_tolerance
stop_tolerance: 0.01   #   (relative) over stop_patience iterations
objective: stability   # or displacement
cost: held             # or paper (Eq. 6 as published; see hoe_train.refine.config.CostConfig)
without: []            # cost terms switched off
hand_scale: 0.006      # held form: the trust region's scale [m], the estimate's uncertainty
penetration_scale: 0.004  # held form: C_P = (deepest interpenetration / this)^2 [m]
links: ellipsoid       # or mesh (hand links as mesh segments)
object: mesh           # the reference mesh (hull if convex, convex decomposition if not), hull, decompose or ellipsoid
backend: auto
device: null
threads: null
workers: null          # processes: null (1, or one per devices entry), N or auto
devices: null          # GPUs: null, all, or a list such as [0, 1]
batch_scenes: 64
contacts: true         # report each refined state's contacts (hoe-refine; eval skips them)
