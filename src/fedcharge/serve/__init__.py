"""Real-time control of real chargers: ``fedcharge serve``, an OCPP 2.0.1 / 2.1 CSMS that runs the learned policy.

``charge_points.py`` the charge points let in (the file, password hashes); ``ev_session.py`` one plugged-in EV
from its charger's messages to the MDP's state; ``control.py`` its config, environment and controller;
``site.py`` the site limit; ``price_feed.py`` the prices (the run's, or ``--prices FILE``); ``store.py`` the
SQLite record; ``csms.py`` the CSMS (OCPP over WebSockets, the control on each reading); ``simulator.py``
``fedcharge charge-point``, simulated EVs at its charge points.
"""

#: wall seconds a session's step waits, once its hour has begun, for its charger's reading of the hour (a charger
#: that sends none is stepped then); also how long a plug-in waits for its charger to say its SoC and departure
#: before the charge-point file's defaults are used
GRACE_S = 5.0
