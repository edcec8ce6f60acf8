# Scale on live avatars per pod (exported as vinn_live_avatars), through the Prometheus
# adapter's custom metrics API. One pod carries about 1,000 lockstep avatars at 60 ticks
# per second on 2 cores (README); scale out well before that.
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
        target: {type: AverageValue, averageValue: "600"}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300   # streams are long; do not flap
