# The paper's exploration: the actor's draws, after a uniform random warm-up, unscreened.
name: none
