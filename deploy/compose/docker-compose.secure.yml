# TLS and bearer tokens for the compose stack, layered over docker-compose.yml. Create the files in
# ./secrets/ first (README, "Security": a certificate for `localhost`, its key, a token file), then
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build -d
#   lanet predict --addr localhost:50051 --tls-ca secrets/ca.crt --token-file secrets/tokens …
# Compose mounts each file at /run/secrets/<name>, read-only, with the host file's owner and mode:
# the image's user (uid 10001) must be able to read them. /metrics stays plain HTTP on the compose
# network, where Prometheus scrapes it; the HEALTHCHECK uses the plaintext health-only listener.
services:
  lanet:
    environment:
      LANET_TLS_CERT: /run/secrets/lanet-tls-cert
      LANET_TLS_KEY: /run/secrets/lanet-tls-key
      LANET_AUTH_TOKEN_FILE: /run/secrets/lanet-tokens
    secrets:
      - lanet-tls-cert
      - lanet-tls-key
      - lanet-tokens

secrets:
  lanet-tls-cert:
    file: ./secrets/tls.crt
  lanet-tls-key:
    file: ./secrets/tls.key
  lanet-tokens:
    file: ./secrets/tokens
