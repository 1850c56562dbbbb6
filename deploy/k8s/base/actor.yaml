# Actors: stateless, scale with the fleet (each replica gets its own id and episode plan: --id auto).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: corevla-actor
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: actor}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: actor}
    spec:
      containers:
        - name: actor
          image: corevla:latest
          imagePullPolicy: IfNotPresent
          args: ["actor", "--connect", "tcp/corevla-router:7447", "--id", "auto", "--set", "actor.policy=registry:@champion", "--forever"]
          readinessProbe:
            exec:
              command: ["corevla", "health", "--role", "actor", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 20
            periodSeconds: 10
            timeoutSeconds: 8
          livenessProbe:
            exec:
              command: ["corevla", "health", "--role", "actor", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 300
            periodSeconds: 30
            timeoutSeconds: 8
            failureThreshold: 4
          resources:
            requests: {cpu: "1", memory: 1Gi}
