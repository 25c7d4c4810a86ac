"""The diagnoser itself: pure, fixed-step, no I/O, no clock, no thread.

Receive checks (``rx``) -> tick record (``tick``) -> Kalman derivatives (``kalman``) and
residuals (``residuals``, ``signature``) -> evaluation (``evaluation``) -> isolation
(``isolation``) -> monitor rules (``diagnostics``) -> Dem (``dem``, ``dtc``) -> output
frames (``tx``). ``diagnoser.DiagnoserCore`` is one tick of all of it after the receive
path; ``ecu.Ecu`` adds the receive path and ``ecu.FrameClock``, the one rule that turns
frame times into tick times. The shells (``ecu_fdi.shell``) own buses, files and clocks.
See ``docs/architecture.md``.
"""
