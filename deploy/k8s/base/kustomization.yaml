# kubectl apply -k deploy/k8s/base      (the GPU learner: kubectl apply -k deploy/k8s/gpu)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - router.yaml
  - queue.yaml
  - registry.yaml
  - learner.yaml
  - controller.yaml
  - actor.yaml
  - oracle.yaml
