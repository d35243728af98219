"""Input and output that every layer may use: TOML reading with located one-line errors
(:mod:`.config`), atomic file writes (:mod:`.atomic`), what made a result (:mod:`.provenance`),
optional extras (:mod:`.optional`).

May import: nothing else of crabgait_jax (the bottom layer).
"""
