apiVersion: apps/v1
kind: Deployment
metadata:
  name: planner
spec:
  replicas: 3
  template:
    spec:
      containers:
        - name: planner
          env:
            - name: COMPDIFFUSER_COMPUTE_THREADS
              value: "4"
          resources:
            requests:
              cpu: "4"
              memory: 3Gi
            limits:
              cpu: "4"
              memory: 6Gi
