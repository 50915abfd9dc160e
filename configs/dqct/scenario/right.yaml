# The right scenario: training instances from its seeded generator (a pool drawn once),
# evaluation on its 100 fixed test instances (never drawn in training).
name: right
pool_size: 256       # training instances generated once and drawn at every reset
hard_fraction: 0.3   # share of the pool drawn from the hard regime (own seed stream)
