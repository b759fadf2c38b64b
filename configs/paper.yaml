# The paper's set-up (docs/model.md §1–§6): every value spelled out. Built-in defaults are the same,
# so `fedcharge train` with no --config runs this too.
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

observation:
  hour_of_day: false          # the paper's state (n + 6); true appends sin/cos of the hour of day

sac:
  actor_hidden: [128, 128, 128, 128]
  critic_hidden: [128, 128, 128]
  lr_actor: 1.0e-3
  lr_critic: 1.0e-2
  lr_alpha: 1.0e-2
  batch_size: 128
  buffer_size: 100000
  gamma: 0.99
  tau: 0.005
  critic: q                   # the paper: networks Q_k(s, a). post_decision: Q_k = r(s, a) + W_k(post-decision
                              # state), the step's reward computed exactly (fedcharge.learner.post_decision)

federation:
  mode: federated             # federated | local | centralized
  agents: [standard, early, overtime]
  num_rounds: 250
  episodes_per_round: 1
  weighting: equal            # equal (paper) | samples
  eval_every: 10
