"""Learning: the value network, its look-ahead policy, episode collection, replay and Algorithm 1."""
