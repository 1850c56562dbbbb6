# The learner worker: rounds on request (the controller asks), published through the registry
# service. It trains on the CPU; the `gpu/` overlay requests one GPU and sets learner.device.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: corevla-learner
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: learner}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: learner}
    spec:
      containers:
        - name: learner
          image: corevla:latest
          imagePullPolicy: IfNotPresent
          args: ["learner", "serve", "--connect", "tcp/corevla-router:7447", "--on-request", "--workdir", "/data"]
          volumeMounts:
            - {name: data, mountPath: /data}
          readinessProbe:
            exec:
              command: ["corevla", "health", "--role", "learner", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 8
          livenessProbe:
            exec:
              command: ["corevla", "health", "--role", "learner", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 120
            periodSeconds: 30
            timeoutSeconds: 8
            failureThreshold: 4
          resources:
            requests: {cpu: "2", memory: 4Gi}
      volumes:
        - name: data
          emptyDir: {}
