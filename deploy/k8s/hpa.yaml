# Scale on live avatars per pod (exported as vinn_live_avatars), through the Prometheus
# adapter's custom metrics API. Measured on 2 cores (README, "How far one pod goes"): a
# lockstep crowd of 100 avatars runs at 143 ticks per second, one of 1,000 at 25; so keep
# a pod at a few hundred avatars for 60 Hz simulations.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vinn
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: vinn}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric: {name: vinn_live_avatars}
        target: {type: AverageValue, averageValue: "300"}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300   # streams are long; do not flap
