# Opt-in: publish the zenoh router's port on the host, for actors (or an operator's `adp status`) on other
# machines. The router accepts only mutual-TLS clients with a certificate from the deployment's CA (and its
# access-control rules apply to them), so this exposes nothing to a client without credentials.
#   ADP_CREDENTIALS=... GRAFANA_ADMIN_PASSWORD=... docker compose -f compose.yaml -f compose.expose-router.yaml up
# ROUTER_BIND picks the host address (default every interface); the router certificate must name the host
# clients connect to (`adp certs init DIR --host HOST`).
services:
  router:
    networks: [internal, edge]  # an internal network cannot publish a port
    ports:
      - {target: 7447, published: "7447", host_ip: "${ROUTER_BIND:-0.0.0.0}"}
