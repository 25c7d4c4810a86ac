"""The bench: plant and diagnoser together, judged from the bus.

The only part of the project that may import both ``plant_sim`` and ``ecu_fdi`` beyond
the contract. ``plant`` is the seam a plant plugs into (the simulator, or a recorded
drive), ``hil`` is ``fdi-hil``, ``campaign`` is ``fdi-campaign``. See
``docs/architecture.md``.
"""
