# Any role of a secured deployment: trust the CA, name the user, read its password from the
# environment (never from a file of the project). Set user per role: actor-<site>, worker-<n>,
# learner, controller, queue, registry, or admin for a person at the CLI.
#   COREVLA_ZENOH_PASSWORD=... corevla actor --config deploy/secure/role.yaml --set zenoh.user=actor-site1 \
#       --connect tls/CONTROL:7447 --id auto --set actor.policy=registry:@champion --forever
zenoh:
  tls:
    root_ca: /etc/corevla/tls/ca.pem
  user: actor
  password_env: COREVLA_ZENOH_PASSWORD
