apiVersion: v1
kind: Namespace
metadata:
  name: stwam
  labels:
    app.kubernetes.io/part-of: stwam-serve
