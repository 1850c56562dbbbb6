# The zenoh router every role connects to (the control node's); expose it to other sites
# (a second router with `corevla router --connect tcp/<this>:7447`) through a LoadBalancer.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: corevla-router
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: router}
    spec:
      containers:
        - name: router
          image: corevla:latest
          imagePullPolicy: IfNotPresent
          args: ["router", "--listen", "tcp/0.0.0.0:7447"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 20
          resources:
            requests: {cpu: 250m, memory: 256Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: corevla-router
  namespace: corevla
  labels: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: corevla, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
