"""Monte Carlo validation campaigns of the diagnoser (``fdi-campaign``).

* :mod:`.spec`: the campaign spec (TOML) and the seeded draw of each run;
* :mod:`.run`: one run, plant frames straight into the ECU, and its scoring;
* :mod:`.execute`: where runs execute (this process, a local pool, a Dask cluster);
* :mod:`.report`: the figures, ``summary.md`` and the plots;
* :mod:`.cli`: the command.

It lives in ``plant_sim`` because it drives the plant; the diagnoser never imports it.
"""
