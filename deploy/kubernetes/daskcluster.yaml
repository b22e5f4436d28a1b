# The workers every campaign shares: a DaskCluster of the dask-kubernetes operator (install the
# operator first: helm install --repo https://helm.dask.org dask-kubernetes-operator ...). The
# scheduler's Service is tessera-scheduler:8786, which the service's TESSERA_CLUSTER names.
# Workers: one thread each (the fit uses one core per block); scale with
#   kubectl scale daskcluster tessera --replicas=16
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: tessera
  labels: {app.kubernetes.io/part-of: tessera}
spec:
  scheduler:
    spec:
      containers:
        - name: scheduler
          image: ghcr.io/example/tessera:0.1.0
          args: [dask, scheduler, --host, 0.0.0.0, --port, "8786", --dashboard-address, ":8787"]
          ports:
            - {name: tcp-comm, containerPort: 8786, protocol: TCP}
            - {name: http-dashboard, containerPort: 8787, protocol: TCP}
          readinessProbe:
            httpGet: {path: /health, port: http-dashboard}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: tessera
        dask.org/component: scheduler
      ports:
        - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
        - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
  worker:
    replicas: 4
    spec:
      containers:
        - name: worker
          image: ghcr.io/example/tessera:0.1.0
          args: [dask, worker, --name, $(DASK_WORKER_NAME), --nthreads, "1", --memory-limit, 6GiB,
                 --dashboard-address, ":8788", --local-directory, /scratch]
          env:
            # the job's S3 credentials (the task reads and writes the store itself)
            - name: AWS_ACCESS_KEY_ID
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: s3-access-key}}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: s3-secret-key}}
            - {name: DASK_DISTRIBUTED__WORKER__PRELOAD, value: "[\"workers.runtime.preload\"]"}
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
          ports:
            - {name: http-dashboard, containerPort: 8788, protocol: TCP}
          resources:
            requests: {cpu: "1", memory: 6Gi}   # one 24 Mpx x 50-image tile's blocks in flight
            limits: {memory: 7Gi}
          volumeMounts:
            - {name: scratch, mountPath: /scratch}
      volumes:
        - name: scratch
          emptyDir: {sizeLimit: 40Gi}   # a tile's staged capture files; no shared file system
