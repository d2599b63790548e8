# An example overlay: its own namespace, a pinned image, three replicas at least, larger pods.
#   kubectl apply -k docker/k8s/overlays/example
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: planning
resources:
  - namespace.yaml
  - ../../base
images:
  - name: compdiffuser-planner
    newName: registry.example.com/robotics/compdiffuser-planner
    newTag: "0.9.0"
patches:
  - path: planner-resources.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: planner
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 3
