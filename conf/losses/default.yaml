# Weights of each term of L_S1 / L_S2 (paper Eqs. 3-4); a weight of 0 switches a term off
# (e.g. `losses.weights.penetration=0` is the paper's "without L_in" ablation).
penetration: true
weights:
  beta: 1.0
  theta: 1.0
  joints: 1.0
  heatmaps: 1.0
  zmaps: 1.0
  masks: 1.0
  penetration: 0.1
  phi: 1.0
  projection: 1.0
