# Oracle takeover workers: stateless, scale with the queue's depth.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: corevla-oracle
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: oracle}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: oracle}
  template:
    metadata:
      labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: oracle}
    spec:
      containers:
        - name: oracle
          image: corevla:latest
          imagePullPolicy: IfNotPresent
          args: ["takeover", "--worker", "oracle", "--connect", "tcp/corevla-router:7447"]
          readinessProbe:
            exec:
              command: ["corevla", "health", "--role", "takeover", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 20
            periodSeconds: 10
            timeoutSeconds: 8
          livenessProbe:
            exec:
              command: ["corevla", "health", "--role", "takeover", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 300
            periodSeconds: 30
            timeoutSeconds: 8
            failureThreshold: 4
          resources:
            requests: {cpu: "1", memory: 1Gi}
