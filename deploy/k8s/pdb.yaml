apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: vinn
spec:
  minAvailable: 1
  selector:
    matchLabels: {app: vinn}
