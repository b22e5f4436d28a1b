# kubectl apply -k deploy/kubernetes   (after editing secrets.yaml and the image names)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - secrets.yaml
  - postgres.yaml
  - s3.yaml
  - daskcluster.yaml
  - service.yaml
