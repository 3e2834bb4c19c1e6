# Table 3's rows (paper Sec. 4.4). Each entry: the paper's label; `train`: the train.py overrides
# its network was trained with (rows without one use `checkpoint`); `refine`: the sampler fields
# it changes (conf/refine); `override`: the eval.py override that reproduces the row alone.
# SC. and Disp. (T=120) are always measured with the full cost, Disp. (Hasson) with
# obman_train's protocol. C_S is the state-change part of Eq. 5
# (object translation and rotation, hand pose and translation), C_R the physical part (force,
# torque, contacts); the paper's "w/o C_stab" is read as "without C_R": only the state change
# drives the sampler.
# require_runs: a training ablation without its stage-2 run is an error (false: the row is
# written as "not run" with the command that trains it).
require_runs: false
rows: [no_lin, no_pretrain, no_cs, no_contacts, no_force, no_torque, no_cstab, displacement,
       mesh_links, dof45, paper_cost, full]
defs:
  no_lin:
    label: w/o L_in
    train: [losses.weights.penetration=0]
  no_pretrain:
    label: w/o pre-trained
    train: [stage.init_from=null]
  no_cs:
    label: w/o C_S Opt.
    refine: {without: [object_translation, object_rotation, hand_pose, hand_translation]}
    override: refine.without=[object_translation,object_rotation,hand_pose,hand_translation]
  no_contacts:
    label: w/o L_cnt
    refine: {without: [contacts]}
    override: refine.without=[contacts]
  no_force:
    label: w/o L_frc
    refine: {without: [force]}
    override: refine.without=[force]
  no_torque:
    label: w/o L_tau
    refine: {without: [torque]}
    override: refine.without=[torque]
  no_cstab:
    label: w/o C_stab Opt.
    refine: {without: [force, torque, contacts]}
    override: refine.without=[force,torque,contacts]
  displacement:
    label: Opt. with Disp.
    refine: {objective: displacement}
    override: refine.objective=displacement
  mesh_links:
    label: w/o Ellipsoids
    refine: {links: mesh}
    override: refine.links=mesh
  dof45:
    label: with 45 hinge DoFs (|vartheta| = 48)
    refine: {dof: 45}
    override: refine.dof=45
  paper_cost:
    label: Eq. 6 as published (C_S in m and rad, final pose)
    refine: {cost: paper}
    override: refine.cost=paper
  full:
    label: Ours
    refine: {}
    override: ""
