"""The names of the benchmarks' rule options (the readings of the paper an env lets you pick),
in a module of their own so that configs and the command line list them without loading torch."""

# Pursuit: both predators stepping onto the prey: rule 3 as written, or a collision (rule 4).
BOTH_ONTO_PREY = ("unsupported", "collision")
# PO pursuit: when the reward of Fig. 5c is judged (PartiallyObservablePursuitEnv, rule 4).
REWARD_TIMINGS = ("after_prey_moves", "before_prey_moves")
# What a capture re-places (rule 5): the prey alone, every entity, or nothing.
AFTER_CAPTURE = ("prey", "all", "none")
# What happens when predators' moves meet (rule 1): they are blocked, or they collide and pay.
COLLISIONS = ("blocked", "penalized")
# PO pursuit: the order a predator perceives its teammates in: by index, or by perception
# (sorted, so that the observation does not depend on which teammate is where).
TEAMMATE_ORDERS = ("index", "sorted")
