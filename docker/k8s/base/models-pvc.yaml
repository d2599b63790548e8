# The model repository (<models>/<name>/<version>/, as in models/ of this repository), shared read-only by
# every replica. Publish a new version by copying it under a temporary name and renaming it, then send
# SIGHUP or call ReloadModels (docs/RELIABILITY.md).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: planner-models
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 1Gi
