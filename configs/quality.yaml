# Tuned set-up for the quality benchmark (issue 4 §6): the paper's battery, users, reward, prices and
# network sizes unchanged; what differs: the training budget (rounds x episodes), SAC settings
# (lr_critic, tau, learning_starts, target_entropy, obs_transform, critic_loss, critic), the state
# (psi_t instead of the 24-h window, a 12-h price-model forecast, the hour of day) and the days the
# agents train on (synthetic days of the price model fitted on the training hours).
# Every difference from configs/paper.yaml is marked "# quality:" with the reason and the
# measurement behind it (CAISO 2017 file, 2-core box, share of optimal savings per user type
# standard / early / overtime; the tuning history below is on the default 200 evaluation sessions
# each, the last lines on this file's 1000):
#   paper.yaml   (250 rounds x 1 episode):  federated 0.626 / 0.547 / 0.437, local 0.601 / 0.450 / 0.416
#   150 x 10, symlog, target_entropy -3, no hour: federated 0.698 / 0.685 / 0.509, local 0.698 / 0.668 / 0.546
#   200 x 20, + hour of day:                     federated 0.740 / 0.727 / 0.588, local 0.700 / 0.702 / 0.530
#   200 x 40, learning_starts 2000, tau 0.01:    federated 0.771 / 0.750 / 0.625, local 0.744 / 0.731 / 0.618
#   + psi_t only, 12-h profile forecast, Huber:  federated 0.778 / 0.768 / 0.726 (mean 0.757),
#                                                local 0.783 / 0.777 / 0.674 (mean 0.745)
#   + model forecast, synthetic days:            federated 0.816 / 0.805 / 0.721 (mean 0.781),
#                                                local 0.795 / 0.793 / 0.709 (mean 0.765);
#                                                more federated runs: 0.811 / 0.819 / 0.725, 0.817 / 0.811 / 0.730
#   + post-decision critic:                      federated 0.820 / 0.822 / 0.743 (mean 0.795),
#                                                local 0.808 / 0.822 / 0.735 (mean 0.788)
#   + training-hours price model fitted on the training hours alone (before: evaluation hours
#     filled with medians counted as data, which halved the residual scale; session 5), 200 rounds:
#                                                federated 0.808 / 0.819 / 0.728 (mean 0.785),
#                                                local 0.808 / 0.807 / 0.747 (mean 0.787)
#   the same, 120 rounds, 200 sessions:          federated 0.816 / 0.826 / 0.758 (mean 0.800),
#                                                local 0.813 / 0.814 / 0.743 (mean 0.790);
#                                                federation.seed 1: federated 0.818 / 0.824 / 0.748
#                                                (0.797), local 0.807 / 0.812 / 0.733 (0.784);
#                                                MPC 0.835 / 0.830 / 0.767 (a favourable draw, see evaluation:)
#   THIS FILE (120 rounds, 1000 sessions):       federated 0.783 / 0.824 / 0.678 (mean 0.762),
#                                                local 0.775 / 0.818 / 0.667 (mean 0.753);
#                                                federation.seed 1 (runs re-scored on the same sessions):
#                                                federated 0.777 / 0.825 / 0.687 (0.763), local 0.776 /
#                                                0.820 / 0.667 (0.754)
#   references on the same 1000 sessions: MPC (price-model forecast) 0.799 / 0.835 / 0.710,
#   threshold 0.474 / 0.612 / 0.259
# Time, the whole benchmark alone on the 2-core box of session 6: 27.0 min (training 11.8 + 11.9 min,
# evaluation with MPC 98 + 98 s; target: within 30 min). Session 5, 200 sessions: 24.5 min.
# The 0.80 target is reached for early only; standard 0.783 (MPC 0.799) and overtime 0.678 (MPC 0.710)
# fall short, as does every causal controller measured on overtime (README, "Beyond the paper's set-up").
# Run: /work/venv/bin/python benchmarks/quality.py --config configs/quality.yaml
battery:
  capacity_kwh: 60.0          # reporting only (kWh, kW, $)
  a_min: -0.2                 # discharge per hour, fraction of capacity
  a_max: 0.2                  # charge per hour, fraction of capacity
  efficiency: 0.98            # eta, SoC' = SoC + eta * a
  driving_consumption_per_h: 0.05

users:
  # arrival / departure ~ Normal(mean, std) hours of the day; departure past 24 h = next day
  types:
    - name: standard          # user 1, NHTS 2017
      home:   {arrival_mean_h: 18.8, arrival_std_h: 1.6, departure_mean_h: 9.1,  departure_std_h: 1.3}
      office: {arrival_mean_h: 9.8,  arrival_std_h: 1.9, departure_mean_h: 18.4, departure_std_h: 1.1}
      public: {arrival_mean_h: 11.6, arrival_std_h: 1.6, departure_mean_h: 15.6, departure_std_h: 1.7}
      soc_departure: [0.85, 0.95]
      anxious_duration_h: [1.0, 4.0]
    - name: early             # user 2: early to work, early home
      home:   {arrival_mean_h: 16.8, arrival_std_h: 1.6, departure_mean_h: 7.2,  departure_std_h: 1.2}
      office: {arrival_mean_h: 9.0,  arrival_std_h: 1.9, departure_mean_h: 15.4, departure_std_h: 1.1}
      public: {arrival_mean_h: 11.6, arrival_std_h: 1.6, departure_mean_h: 15.6, departure_std_h: 1.7}
      soc_departure: [0.85, 0.90]
      anxious_duration_h: [1.0, 2.0]
    - name: overtime          # user 3: works overtime, home late
      home:   {arrival_mean_h: 22.5, arrival_std_h: 1.6, departure_mean_h: 10.8, departure_std_h: 1.2}
      office: {arrival_mean_h: 11.6, arrival_std_h: 1.5, departure_mean_h: 21.4, departure_std_h: 1.8}
      public: {arrival_mean_h: 11.6, arrival_std_h: 1.6, departure_mean_h: 15.6, departure_std_h: 1.7}
      soc_departure: [0.90, 0.95]
      anxious_duration_h: [2.0, 4.0]
  d2_mean: 9.0
  d2_std: 1.0
  d2_bounds: [6.0, 12.0]
  initial_soc: [0.0, 0.95]
  min_session_h: 2

reward:
  sigma_p: 8.0
  sigma_x: 15.0
  sigma_d: 35.0
  price_scale: 0.1            # $/MWh -> ¢/kWh

prices:
  source: model               # offline default: the price model fitted on CAISO 2017 DLAP_PGAE
  # source: caiso             # the real file (not shipped):
  # path: ../../shared/data/CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx   # relative to this file
  region: DLAP_PGAE-APND
  model_start: "2017-01-01"
  model_days: 170
  model_seed: 2017
  history_h: 23               # n: the state holds psi_{t-n} .. psi_t
  train_last_day_of_month: 20
  train_synthetic_days: 1000  # quality: paper 0 (train on the 119 real training days). Training
                              # sessions on 1,000 days generated by the price model fitted on the
                              # training hours only: with an informative forecast in the state (below)
                              # the policy otherwise learns the real training days by heart (screen,
                              # overtime, one agent, 100-150 x 40: a model forecast blended with
                              # yesterday's prices, trained on the real days: 0.64 on evaluation days
                              # vs 0.73 on training days; the model forecast trained on synthetic
                              # days: 0.71 on evaluation days, still rising at 150 rounds)

observation:
  price_history_h: 0          # quality: paper n = 23 (prices.history_h). With the 24-h window in the
                              # state the policy memorises the 119 training days: on held-out days
                              # of those same training days it reached 0.78-0.80 of the optimal
                              # savings (overtime, one agent, 150 x 40) but only 0.60-0.62 on
                              # evaluation days. With psi_t alone (plus the profile forecast below)
                              # the two agree and evaluation rises to 0.66-0.69 (screen, same sessions)
  price_forecast_h: 12        # quality: paper 0. A causal forecast of the next 12 hours' prices ...
  price_forecast_source: model  # ... from the price model fitted on the training hours, given the
                              # prices seen so far: the MPC reference's forecast. The training-day
                              # mean by weekday/weekend x hour ("profile") gave federated
                              # 0.778 / 0.768 / 0.726; this with the synthetic days above
                              # 0.816 / 0.805 / 0.721 (a second run 0.811 / 0.819 / 0.725)
  hour_of_day: true           # quality: paper false (state n + 6). The policy otherwise has to infer
                              # the hour (and so the daily price shape) from the price window; the
                              # MPC reference knows it. With it (and 200 x 20): federated +0.04..0.08
                              # per type over the same set-up at 150 x 10 without it

sac:
  actor_hidden: [128, 128, 128, 128]
  critic_hidden: [128, 128, 128]
  lr_actor: 1.0e-3
  lr_critic: 1.0e-3           # quality: paper 1e-2 (high for Adam with rewards up to ~1e2 at price spikes)
  lr_alpha: 1.0e-2
  batch_size: 128
  buffer_size: 100000
  gamma: 0.99
  tau: 0.01                   # quality: paper 0.005; faster-moving targets with the larger budget
  learning_starts: 2000       # quality: default 128; a first batch of varied sessions before updating
  target_entropy: -3.0        # quality: paper -dim(A) = -1 (normalised-action scale); a more
                              # deterministic behaviour policy is closer to the deterministic mean
                              # action that is evaluated (screen D vs B: +0.01..0.02 per type)
  updates_per_step: 1.0       # as the paper; 2.0 measured no better (screen C) at 2x the cost
  critic_loss: huber          # quality: paper MSE. Price spikes (~$900/MWh: rewards of ~1e2) dominate a
  huber_delta: 5.0            # squared loss; Huber (delta 5) +0.03 over MSE in the screen above
  critic: post_decision       # quality: paper q. Q_k(s, a) = r(s, a) + W_k(post-decision state): the step's
                              # reward and SoC' are computed exactly, the networks learn only what follows
                              # (fedcharge.learner.post_decision). Federated 0.817 / 0.811 / 0.730 ->
                              # 0.820 / 0.822 / 0.743, local 0.795 / 0.793 / 0.709 -> 0.808 / 0.822 / 0.735;
                              # one overtime agent at 50 rounds 0.662-0.687 -> 0.701-0.716
  obs_transform: symlog       # quality: learner-side sign(x) log(1 + |x|) of the observation; the
                              # env's price z-scores reach ~20 at the $900 spikes (screen B)

federation:
  mode: federated             # federated | local | centralized
  agents: [standard, early, overtime]
  num_rounds: 120             # quality: paper 250; fewer Flower rounds (~0.5 s overhead each) ...
                              # (200 -> 120: federated 0.808 / 0.819 / 0.728 -> 0.816 / 0.826 / 0.758,
                              # local 0.808 / 0.807 / 0.747 -> 0.813 / 0.814 / 0.743; one overtime agent
                              # alone: 0.719 / 0.740 / 0.724 / 0.743 at 25 / 50 / 75 / 100 rounds)
  episodes_per_round: 40      # quality: paper 1; ... but 19x the sessions (4800 per agent): the
                              # paper's 250 sessions per agent are the main shortfall (20 -> 40:
                              # +0.02..0.04 per type, together with tau / learning_starts above)
  weighting: equal            # equal (paper) | samples
  eval_every: 10

evaluation:
  sessions_per_type: 1000     # quality: default 200. The share of a 200-session draw swings by up to
                              # 0.05 per type from draw to draw (the 120-round federated policy on five
                              # 200-session draws, overtime: 0.758 / 0.707 / 0.738 / 0.688 / 0.666);
                              # 1000 sessions narrow the 95 % interval to about +-0.02 (+-0.03 overtime);
                              # evaluation takes ~100 s per run instead of ~20 s
  seed: 12345
