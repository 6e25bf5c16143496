# Prometheus for ADP under compose. Replicas are discovered through Docker's embedded DNS (one A record per
# replica of a service), so `--scale actor=8` is picked up without editing this file.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: adp-actor
    dns_sd_configs:
      - names: [actor]
        type: A
        port: 9100
        refresh_interval: 10s
  - job_name: adp-discriminator
    dns_sd_configs:
      - names: [discriminator, discriminator-trainer]
        type: A
        port: 9100
        refresh_interval: 10s
  - job_name: adp-learner
    dns_sd_configs:
      - names: [learner]
        type: A
        port: 9100
        refresh_interval: 10s
  - job_name: adp-dataset
    dns_sd_configs:
      - names: [dataset]
        type: A
        port: 9100
        refresh_interval: 10s
