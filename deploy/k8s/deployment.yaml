apiVersion: apps/v1
kind: Deployment
metadata:
  name: vinn
  labels: {app: vinn}
spec:
  replicas: 2
  selector:
    matchLabels: {app: vinn}
  template:
    metadata:
      labels: {app: vinn}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # a drain takes VINN_DRAIN_GRACE_S; leave room for it and for in-flight clips
      terminationGracePeriodSeconds: 60
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: vinn
          image: vinn:latest
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8000}
          envFrom:
            - configMapRef: {name: vinn-config}
          resources:
            # one pod = one engine process; it uses 2 cores well (see README, "How far one pod goes")
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          startupProbe:
            grpc: {port: 50051}
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            grpc: {port: 50051}   # grpc.health.v1: NOT_SERVING while draining
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
