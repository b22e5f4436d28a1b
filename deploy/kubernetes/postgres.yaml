# The service's database: one PostgreSQL with a persistent volume.
apiVersion: v1
kind: Service
metadata:
  name: tessera-postgres
  labels: {app.kubernetes.io/name: tessera-postgres, app.kubernetes.io/part-of: tessera}
spec:
  selector: {app.kubernetes.io/name: tessera-postgres}
  ports:
    - {name: postgres, port: 5432, targetPort: 5432}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: tessera-postgres
  labels: {app.kubernetes.io/name: tessera-postgres, app.kubernetes.io/part-of: tessera}
spec:
  serviceName: tessera-postgres
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: tessera-postgres}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tessera-postgres, app.kubernetes.io/part-of: tessera}
    spec:
      containers:
        - name: postgres
          image: postgres:16
          ports:
            - {name: postgres, containerPort: 5432}
          env:
            - {name: POSTGRES_USER, value: tessera}
            - {name: POSTGRES_DB, value: tessera}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: postgres-password}}
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
          readinessProbe:
            exec: {command: [pg_isready, -U, tessera, -d, tessera]}
            periodSeconds: 5
          resources:
            requests: {cpu: 250m, memory: 512Mi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: data, mountPath: /var/lib/postgresql/data}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 10Gi}
