# One address for the service (kube-proxy balances connections, not requests: a single long-lived gRPC
# channel stays on one pod).
apiVersion: v1
kind: Service
metadata:
  name: planner
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/component: planner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
# One DNS A record per ready pod: PlannerClient("dns:///planner-headless.NAMESPACE.svc.cluster.local:50051")
# balances every call over them with gRPC's round_robin and client-side health checking.
apiVersion: v1
kind: Service
metadata:
  name: planner-headless
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/component: planner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
