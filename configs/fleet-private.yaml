# A private fleet: configs/fleet.yaml's 100 EVs (each a Flower client with its own habits, battery and charger)
# under client-level differential privacy and secure aggregation. The policy starts from a pretraining on 10
# simulated EVs drawn from the fleet's public distributions (another seed: no one's data, so no privacy cost),
# then the fleet fine-tunes it privately: each EV joins a round with probability 0.1 (Poisson sampling, which the
# accountant credits), clips its update to L2 norm 0.01, SecAgg+ hides it from the server, and the server adds
# Gaussian noise to the mean (central DP: the guarantee holds against everyone who sees the released models, the
# server trusted with the noiseless mean; docs/model.md §6).
# Run: fedcharge train --config configs/fleet-private.yaml --out runs/private && fedcharge evaluate runs/private
# Measured (docs/results.md §6, real CAISO evaluation days, every EV on 20 sessions of its own with its own
# battery, one run on a 2-core machine): pooled share 0.745 against the MPC's 0.814 (0.92x), median EV 0.727
# (0.90x the MPC's), worst EV 0.34, no EV below uncontrolled charging; epsilon 4.22 at delta 1e-5 after the 20
# private rounds; train 390 s + evaluate 83 s. The private rounds keep the pretrained policy's savings (0.742
# before them); at this noise they add nothing measurable to them.

observation:
  charge_rate: true           # appends the EV's a_max: the shared policy knows which battery it drives
  full_power_hours: true      # hours at full power still needed to SoC_d: the same laxity for every battery size

sac:
  learning_starts: 128        # an EV updates once its buffer holds a batch (256 transitions: from its
                              # second round), not 2,000 (its ninth)

federation:
  num_rounds: 20              # private rounds after the pretraining (each spends privacy)
  episodes_per_round: 20      # sessions each sampled EV trains on per round
  fraction_train: 0.1         # each EV joins a round with probability 0.1: 10 EVs a round on average
  sampling: poisson           # ... independently, as the accountant assumes: epsilon 4.2 (30 without the credit)
  min_available_nodes: 10     # a round starts once 10 EVs are connected
  dp:
    enabled: true             # Flower's client-side fixed clipping + Gaussian noise on the mean
    clipping_norm: 0.01       # L2 bound of an EV's update (its weights minus the global ones)
    noise_multiplier: 1.0     # noise std = 1 x 0.01 / 10 expected EVs, on every weight, each round
    delta: 1.0e-5             # epsilon is reported at this delta (below 1 / 100 EVs)
    max_epsilon: 8.0          # the budget: the 20 rounds spend 4.22 (Poisson-sampled RDP account); a round that
                              # would exceed it is not started
  secagg:                     # Flower's SecAgg+: each EV masks its weights, the server unmasks only the sum
    enabled: true

hybrid:
  enabled: false              # the EVs differ (battery, charger, habits): the hybrid is not played EV by EV

pretrain:
  rounds: 40                  # rounds on 10 simulated EVs, each every round, no DP (RUN_DIR/pretrain)

fleet:
  size: 100                   # EVs, one Flower client each
  seed: 0                     # EV i's variation is drawn from [seed, i]
  arrival_shift_std_h: 0.75   # an EV's arrivals are its type's, shifted by ~N(0, 0.75^2) h (every place)
  departure_shift_std_h: 0.75 # likewise its departures
  soc_departure_shift_std: 0.02  # its SoC_d range shifted by ~N(0, 0.02^2)
  capacity_kwh: [40.0, 100.0] # its battery ~ U[40, 100] kWh
  charger_kw: [7.2, 11.5]     # its home charger ~ U[7.2, 11.5] kW: a_max = kW / capacity per hour
