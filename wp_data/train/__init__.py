"""Training stage: shards (decode once), the World Pilot policy, the loop, recipes, runtime."""
