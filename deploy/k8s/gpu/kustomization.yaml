# The same deployment with the learner on one GPU (an image built with a CUDA torch:
# docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 ...).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - target: {kind: Deployment, name: corevla-learner}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/resources/limits
        value: {nvidia.com/gpu: 1}
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --set
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: learner.device=cuda
