# A Kubernetes Indexed Job running one slice of a bulk run per pod: every pod runs the same
# command with --shard $JOB_COMPLETION_INDEX/N over a shared volume; merge when it completes:
#
#   kubectl apply -f docs/k8s-bulk-job.yaml
#   kubectl wait --for=condition=complete job/dmdflow-augment --timeout=24h
#   kubectl run dmdflow-merge --rm -i --restart=Never --image=dmdflow:latest \
#     --overrides='...same volume...' -- dmdflow merge /data/out/augment
#
# A pod that fails is retried (backoffLimitPerIndex): done inputs are skipped.
apiVersion: batch/v1
kind: Job
metadata:
  name: dmdflow-augment
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: dmdflow
          image: dmdflow:latest
          command: ["sh", "-c"]
          args:
            - >-
              dmdflow run graphs/augment.toml
              --inputs '/data/logs/**/*.mcap'
              --out /data/out/augment
              --jobs 4
              --shard "${JOB_COMPLETION_INDEX}/16"
          resources:
            requests: { cpu: "8", memory: 16Gi }
            limits: { memory: 16Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: dmdflow-data }
