# The DC screen (beyond the paper; gridrl.training.exploration.ScreenedExploration): every training action, the
# random warm-up's included, is the first of `candidates` draws with the fewest monitored elements DC-predicted
# above `margin` x their limit.
name: dc
candidates: 64        # draws screened per training action
margin: 0.93          # x each monitored element's limit
uniform: 0            # after the warm-up, this many uniform draws behind the actor's, taken only where none of the
                      #   actor's is predicted safe
teach_loading: 1.03   # each row's first draw predicted to load an element this much is stored in the replay buffer
                      #   unexecuted, with the DC-predicted overflow's reward and cost (null: off)
