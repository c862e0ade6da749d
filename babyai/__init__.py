"""BabyAI-C: language-conditioned navigation in BabyAI (minigrid) under environment-level visual shifts.

A second benchmark that this project did not design: BabyAI's levels, its bot and its
procedurally generated layouts come from Farama's `minigrid`; assetbridge adds the
visual shifts, a DUET-shaped policy, and the same agents and protocols as DigitNav-C.
Needs the [babyai] extra.
"""
