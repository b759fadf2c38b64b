# The quality benchmark's set-up: fedcharge's default set-up (the policy and the hybrid controller), scored on 1000
# evaluation sessions per user type instead of 200 (a 95 % interval of about +-0.02 on the share instead of +-0.04).
# Run: python benchmarks/quality.py --config configs/quality.yaml   (real CAISO 2017 evaluation days)
#      add --modes federated --controllers uncontrolled,mpc,optimal for the hybrid against the MPC alone
# Measured (docs/results.md §3, §14, one run, 2 cores): share of optimal savings, hybrid 0.815 / 0.845 / 0.737
# (standard / early / overtime), the MPC 0.799 / 0.835 / 0.710 (hybrid - MPC pooled +0.016, paired 95 %
# [+0.011, +0.021]), the policy 0.785 / 0.825 / 0.686; federated training 1.2-2.3x the policy alone's (221 s).

evaluation:
  sessions_per_type: 1000     # evaluation sessions per user type
