"""The main job's report (:mod:`.writer`), the figures of a run (:mod:`.plots`) and of a
Monte-Carlo campaign (:mod:`.campaign`).

Layering: may import every package but :mod:`eha_design.cli`."""
