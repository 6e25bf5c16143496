apiVersion: 1
providers:
  - name: adp
    folder: ADP
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
