# A fleet of 100 EVs, each a Flower client with its own habits and battery, 10 of them sampled per
# round, with differential privacy (Flower's client-side clipping, server-side noise and RDP accountant)
# and secure aggregation (Flower's SecAgg+: the server sees only the sum of a round's EVs).
# fedcharge's default set-up otherwise (`fedcharge config show -c configs/fleet.yaml --diff`). The EVs
# are drawn from the three user types (EV i: type i mod 3) with personal variation (the fleet section).
# Run: fedcharge train --config configs/fleet.yaml --out runs/fleet   (add --rounds 3 for a trial)
# Measured (80 rounds, 100 EVs x 20 sessions of their own, docs/results.md §6, before the plumbing
# refactor, which left seeded figures bit for bit the same): with DP at sigma 4 the policy loses the
# savings (pooled share -3.72 against the MPC's 0.852); epsilon 12.3 at delta 1e-5 (Flower's accountant,
# recomputed by tests/test_config.py).

observation:
  charge_rate: true           # appends the EV's a_max: the shared policy knows which battery it drives

sac:
  learning_starts: 256        # transitions in the buffer before the first update (an EV is sampled about
                              # every 10th round: it starts updating in its first one)

federation:
  fraction_train: 0.1         # Flower's FedAvg samples 10 % of the connected EVs (10 of 100) a round
  min_available_nodes: 10     # a round starts once 10 EVs are connected
  dp:                         # at 10 EVs a round the noise outweighs the updates: the policy loses its
                              # savings (docs/results.md §6); enabled: false trains without DP
    enabled: true             # Flower's client-side fixed clipping + Gaussian noise on the mean
    clipping_norm: 0.05       # L2 bound of an EV's update (its weights minus the global ones)
    noise_multiplier: 4.0     # noise std = 4 x 0.05 / 10 sampled EVs, on every weight, each round
    delta: 1.0e-5             # epsilon is reported at this delta (below 1 / 100 EVs)
    max_epsilon: 12.5         # the budget: 80 rounds spend epsilon = 12.3 at delta 1e-5 (Flower's RDP
                              # accountant, no credit taken for the sampling); a round beyond it is refused
  secagg:                     # Flower's SecAgg+: each EV masks its weights, the server unmasks only the sum
    enabled: true
    num_shares: 1.0           # an EV's secret is split among all the round's EVs ...
    reconstruction_threshold: 0.67  # ... and 2/3 of them unmask an EV that dropped out mid-round
    clipping_range: 8.0       # weights within +-8 (an EV with a larger one fails its round) ...
    quantization_range: 4194304     # ... quantised to 2^22 levels: the mean is exact to 3.8e-6 a weight

fleet:
  size: 100                   # EVs, one Flower client each
  seed: 0                     # EV i's variation is drawn from [seed, i]
  arrival_shift_std_h: 0.75   # an EV's arrivals are its type's, shifted by ~N(0, 0.75^2) h (every place)
  departure_shift_std_h: 0.75 # likewise its departures
  soc_departure_shift_std: 0.02  # its SoC_d range shifted by ~N(0, 0.02^2)
  capacity_kwh: [40.0, 100.0] # its battery ~ U[40, 100] kWh
  charger_kw: [7.2, 11.5]     # its home charger ~ U[7.2, 11.5] kW: a_max = kW / capacity per hour

