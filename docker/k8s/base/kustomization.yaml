# The planner on Kubernetes: a Deployment of replicas, a ClusterIP Service (one address, connection-level
# balancing), a headless Service (one DNS record per ready pod, for PlannerClient's client-side
# round_robin: dns:///planner-headless.<namespace>.svc.cluster.local:50051), a PodDisruptionBudget, an
# autoscaler on CPU, and the models volume. Render: kubectl kustomize docker/k8s/base (docs/SCALING.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: compdiffuser-planner
      app.kubernetes.io/part-of: compdiffuser
    includeSelectors: true
resources:
  - deployment.yaml
  - services.yaml
  - pdb.yaml
  - hpa.yaml
  - models-pvc.yaml
