# Batch detection over a KITTI-layout data set, split across pods by a Kubernetes Indexed Job:
# pod k runs `monopair detect --data /data --shard k/N` and writes its frames' KITTI label
# files to /out (shared by all pods, one file per frame, so nothing has to be merged).
#   kubectl apply -k deploy/k8s/batch      # then: kubectl wait --for=condition=complete job/monopair-batch
#   monopair eval --gt DATA/training/label_2 --pred OUT --split DATA/ImageSets/val.txt
# Real photographs get the model's depth scale; for renderings add --depth-scale 1 to the command.
# Set the claims' names (data: the data set, read-only; out: the predictions) and, with
# completions, N in the command: every frame lands in exactly one shard.
apiVersion: batch/v1
kind: Job
metadata:
  name: monopair-batch
  labels:
    app.kubernetes.io/name: monopair
    app.kubernetes.io/component: batch
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 2  # a failed shard is retried on its own, the others keep their work
  maxFailedIndexes: 0
  podFailurePolicy:
    rules:
      - action: FailIndex  # bad arguments or data (exit 2) will not get better on a retry
        onExitCodes:
          operator: In
          values: [2]
  template:
    metadata:
      labels:
        app.kubernetes.io/name: monopair
        app.kubernetes.io/component: batch
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: detect
          image: monopair
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c"]
          args:
            - >-
              exec monopair detect --data /data --split "${SPLIT}" --shard "${JOB_COMPLETION_INDEX}/8"
              --out /out --format kitti --score-threshold 0.1
          env:
            - name: SPLIT
              value: val
            - name: OMP_NUM_THREADS
              value: "2"
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              cpu: "2"
              memory: 768Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
              readOnly: true
            - name: out
              mountPath: /out
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: monopair-data
            readOnly: true
        - name: out
          persistentVolumeClaim:
            claimName: monopair-predictions
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
