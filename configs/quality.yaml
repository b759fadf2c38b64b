# The quality benchmark's set-up: fedcharge's default set-up, scored on 1000 evaluation sessions per
# user type instead of 200 (a 95 % interval of about +-0.02 on the share instead of +-0.04).
# Run: python benchmarks/quality.py --config configs/quality.yaml   (real CAISO 2017 evaluation days)
# Measured (docs/results.md §3, one run, 2 cores): share of optimal savings 0.785 / 0.825 / 0.686
# (standard / early / overtime) against the MPC's 0.799 / 0.835 / 0.710; federated training 221 s.

evaluation:
  sessions_per_type: 1000     # evaluation sessions per user type
