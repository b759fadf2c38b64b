# The hybrid controller: the MPC whose LP also values the SoC it leaves after each step by a correction the
# federation learns (docs/model.md §9), trained beside the policy in the same Flower rounds, on the quality
# benchmark's set-up (fedcharge's default, scored on 1000 evaluation sessions per user type).
# Run: python benchmarks/quality.py --config configs/hybrid.yaml --modes federated --controllers uncontrolled,mpc,optimal
#      (real CAISO 2017 evaluation days), or fedcharge train --config configs/hybrid.yaml --out DIR, then
#      fedcharge evaluate DIR / simulate-week DIR / serve DIR --controller hybrid.
# Measured (docs/results.md §14, one run, 2 cores): share of optimal savings 0.815 / 0.845 / 0.737 (standard / early /
# overtime) against the MPC's 0.799 / 0.835 / 0.710 (hybrid - MPC pooled +0.016, paired 95 % [+0.011, +0.021]) and
# the policy's 0.785 / 0.825 / 0.686; federated training 945 s (the policy alone: ~220 s).

hybrid:
  enabled: true               # each agent also learns the hybrid's correction, 15 of its sessions a round

evaluation:
  sessions_per_type: 1000     # evaluation sessions per user type
