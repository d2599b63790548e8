# Plans are CPU-bound: scale on CPU use against the pod's request (2 cores).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: planner
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: planner
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300   # a new pod costs a model load and warm-up; do not flap
