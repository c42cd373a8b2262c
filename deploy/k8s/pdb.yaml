# At most one pod down for voluntary disruptions (drains, upgrades); with minReplicas 2 one
# always serves.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: ssp-serve
