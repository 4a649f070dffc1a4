apiVersion: v1
kind: Service
metadata:
  name: monopair
  labels:
    app.kubernetes.io/name: monopair
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: monopair
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
