"""The VDC method, symbolically: the design file and its derivation (:mod:`.design`), the
P-function (:mod:`.pfunction`), the command filter (:mod:`.filters`), the machine-checked
proof (:mod:`.verification`, with its bounded decisions in :mod:`.deciding`), the errata
against the seed (:mod:`.errata`), the derivation documents (:mod:`.documents`) and the
proof's text and JSON (:mod:`.proof_report`).

Layering: imports :mod:`eha_design.plant` only; never CasADi."""
