# The control node's router, secured: TLS on its endpoint, a user:password file, and the role
# access control of corevla.security (on by default once users_file is set).
#   corevla router --config deploy/secure/router.yaml --listen tls/0.0.0.0:7447
zenoh:
  tls:
    cert: /etc/corevla/tls/router.pem      # signed by the CA the roles trust (its SAN names the host they dial)
    key: /etc/corevla/tls/router.key
  users_file: /etc/corevla/users.txt       # zenoh's format: user:password, one a line; a user is <role>[-<name>]
  acl: true
