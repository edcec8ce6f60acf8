# gRPC streams are long-lived HTTP/2 connections: a plain (L4) Service balances
# connections, not streams, so one simulator connection sticks to one pod. Spread load
# with several connections per client, client-side balancing over the headless service
# below (grpc "dns:///vinn-grpc-headless:50051" with round_robin), or an L7 proxy that
# understands HTTP/2 (Envoy, Linkerd, Istio, an ingress with backend-protocol GRPC).
apiVersion: v1
kind: Service
metadata:
  name: vinn-grpc
spec:
  selector: {app: vinn}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
---
apiVersion: v1
kind: Service
metadata:
  name: vinn-grpc-headless
spec:
  clusterIP: None
  selector: {app: vinn}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
---
apiVersion: v1
kind: Service
metadata:
  name: vinn-http
spec:
  selector: {app: vinn}
  ports:
    - {name: http, port: 8000, targetPort: http}
