# A fleet of 100 EVs, each a Flower client with its own habits, battery and charger (the fleet section; EV i is of
# user type i mod 3), 10 sampled a round. Its policy starts from a pretraining on 10 simulated EVs drawn from the
# same public distributions with another seed (no one's data), each trained every round; the fleet then fine-tunes
# it by FedAvg, each EV starting at the temperature the pretraining ended at. No DP and no SecAgg+: the server sees
# each sampled EV's weights (the private fleet: configs/fleet-private.yaml).
# Run: fedcharge train --config configs/fleet.yaml --out runs/fleet && fedcharge evaluate runs/fleet
# Measured (docs/results.md §6: real CAISO evaluation days, every EV on 20 sessions of its own with its own
# battery, one run on a 2-core machine): pooled share 0.750 against the MPC's 0.814 (0.92x), median EV 0.735
# (0.91x the MPC's 0.805), worst EV 0.28, no EV below uncontrolled charging or the threshold rule; train 414 s
# (302 s of it the pretraining) + evaluate 53 s.

observation:
  charge_rate: true           # appends the EV's a_max: the shared policy knows which battery it drives
  full_power_hours: true      # hours at full power still needed to SoC_d: the same laxity for every battery size

sac:
  learning_starts: 128        # an EV updates once its buffer holds a batch (256 transitions: from its
                              # second round), not 2,000 (its ninth)

federation:
  num_rounds: 20              # fleet rounds after the pretraining
  episodes_per_round: 20      # sessions each sampled EV trains on per round
  fraction_train: 0.1         # Flower's FedAvg samples 10 % of the connected EVs (10 of 100) a round
  min_available_nodes: 10     # a round starts once 10 EVs are connected

hybrid:
  enabled: false              # the EVs differ (battery, charger, habits): the hybrid is not played EV by EV

pretrain:
  rounds: 40                  # rounds on 10 simulated EVs, each every round, no DP (RUN_DIR/pretrain, reused)

fleet:
  size: 100                   # EVs, one Flower client each
  seed: 0                     # EV i's variation is drawn from [seed, i]
  arrival_shift_std_h: 0.75   # an EV's arrivals are its type's, shifted by ~N(0, 0.75^2) h (every place)
  departure_shift_std_h: 0.75 # likewise its departures
  soc_departure_shift_std: 0.02  # its SoC_d range shifted by ~N(0, 0.02^2)
  capacity_kwh: [40.0, 100.0] # its battery ~ U[40, 100] kWh
  charger_kw: [7.2, 11.5]     # its home charger ~ U[7.2, 11.5] kW: a_max = kW / capacity per hour
