apiVersion: apps/v1
kind: Deployment
metadata:
  name: planner
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0        # a new pod must pass readiness (models loaded and warm) before an old one goes
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: planner
  template:
    metadata:
      labels:
        app.kubernetes.io/component: planner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      # Longer than the server's grace period (COMPDIFFUSER_GRACE_SECONDS): SIGTERM turns health NOT_SERVING,
      # in-flight plans finish, then the process exits by itself.
      terminationGracePeriodSeconds: 40
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: planner
          image: compdiffuser-planner:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          env:
            - name: COMPDIFFUSER_MODELS
              value: /models
            - name: COMPDIFFUSER_GRACE_SECONDS
              value: "30"
            - name: COMPDIFFUSER_LOG_FORMAT
              value: json
            - name: COMPDIFFUSER_COMPUTE_THREADS   # the CPUs the pod may use (resources below)
              value: "2"
            - name: PYTHONDONTWRITEBYTECODE
              value: "1"
            - name: TMPDIR
              value: /tmp
          # Native gRPC probes on grpc.health.v1: SERVING only once every model is loaded, verified and warm.
          startupProbe:              # up to 5 minutes for loading and warm-up before liveness starts
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: planner-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
