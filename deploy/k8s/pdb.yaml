apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: lanet
  labels:
    app.kubernetes.io/name: lanet
spec:
  # Voluntary disruptions (node drains, upgrades) take at most one pod at a time.
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lanet
