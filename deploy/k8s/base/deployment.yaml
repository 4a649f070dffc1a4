apiVersion: apps/v1
kind: Deployment
metadata:
  name: monopair
  labels:
    app.kubernetes.io/name: monopair
    app.kubernetes.io/component: inference
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: monopair
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0  # never below the serving capacity during a rollout
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: monopair
        app.kubernetes.io/component: inference
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # preStop sleep (5 s, endpoints leave the Service) + uvicorn drain
      # (MONOPAIR_SHUTDOWN_TIMEOUT_S, 15 s, >= the 10 s request deadline) + margin
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: monopair
      containers:
        - name: monopair
          image: monopair
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: MONOPAIR_HOST
              value: 0.0.0.0
            - name: MONOPAIR_PORT
              value: "8000"
            # workers x ORT intra-op threads = the CPU limit below (Guaranteed QoS: requests
            # equal limits, so with the static CPU manager the pod owns whole cores)
            - name: MONOPAIR_WORKERS
              value: "1"
            - name: MONOPAIR_INTRA_OP_THREADS
              value: "2"
            - name: MONOPAIR_QUEUE_LIMIT
              value: "8"
            - name: MONOPAIR_REQUEST_TIMEOUT_S
              value: "10"
            - name: MONOPAIR_SHUTDOWN_TIMEOUT_S
              value: "15"
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 512Mi
          startupProbe:  # model load + warm-up: up to 120 s before liveness takes over
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:  # the event loop answers; not /readyz, so a busy pod is not killed
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:  # keep serving while the endpoint is removed everywhere, then SIGTERM
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
