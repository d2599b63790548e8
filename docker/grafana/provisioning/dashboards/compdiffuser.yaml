apiVersion: 1
providers:
  - name: compdiffuser
    folder: CompDiffuser
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
