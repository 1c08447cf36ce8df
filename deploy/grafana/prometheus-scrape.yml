# Prometheus: scrape the vrfb-ems daemon's /metrics (merge into prometheus.yml's scrape_configs).
#
# The daemon serves on 127.0.0.1:9108 by default (observability.metrics_host / metrics_port), so run
# Prometheus on the same machine, or bind the daemon beyond loopback with observability.allow_remote: true
# and observability.token, and give Prometheus the same token (below).
scrape_configs:
  - job_name: vrfb-ems
    scrape_interval: 15s        # the energy counters make daily kWh exact whatever the interval
    scrape_timeout: 5s
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9108"]
        labels:
          site: evora
    # With observability.token set (required beyond loopback):
    # authorization:
    #   type: Bearer
    #   credentials_file: /etc/prometheus/vrfb-ems.token
