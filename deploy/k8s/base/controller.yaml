# The loop's controller: one, with its round record on a persistent volume; it alone moves
# `champion` (through the gate).
apiVersion: v1
kind: Service
metadata:
  name: corevla-controller
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: controller}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: controller}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: corevla-controller
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: controller}
spec:
  serviceName: corevla-controller
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: controller}
  template:
    metadata:
      labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: controller}
    spec:
      securityContext: {runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: controller
          image: corevla:latest
          imagePullPolicy: IfNotPresent
          args: ["run", "--connect", "tcp/corevla-router:7447", "--workdir", "/data", "--rounds", "0"]
          volumeMounts:
            - {name: data, mountPath: /data}
          readinessProbe:
            exec:
              command: ["corevla", "health", "--role", "controller", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 8
          livenessProbe:
            exec:
              command: ["corevla", "health", "--role", "controller", "--connect", "tcp/corevla-router:7447", "--timeout", "3"]
            initialDelaySeconds: 300
            periodSeconds: 30
            timeoutSeconds: 8
            failureThreshold: 4
          resources:
            requests: {cpu: "1", memory: 1Gi}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: {storage: 2Gi}
