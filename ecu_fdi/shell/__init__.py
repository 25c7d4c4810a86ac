"""The shells around the core: they own the bus, the files and the clock.

``replay`` drives the core from a trace's timestamps, ``live`` from a monotonic clock on
a bus, ``cli`` is the ``ecu-fdi`` command; ``verdict`` reads the ECU's own frames back
the way a bench on the bus would, and ``plot`` draws them. See ``docs/architecture.md``.
"""
