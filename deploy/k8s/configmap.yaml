# The run: any subset of `sweep train --config` fields (the paper preset's
# values stand for the rest). Actors take the rest
# (view, environments, seed) from the learner when they register.
apiVersion: v1
kind: ConfigMap
metadata:
  name: sweep-run
data:
  train.toml: |
    seed = 0
    episodes = 10000
    # The actors are this Deployment's pods, not processes the learner starts.
    actors = 0
    transport = "grpc"
    checkpoint_every = 500
