apiVersion: 1
providers:
  - name: lanet
    folder: lanet
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
