# hadolint settings for deploy/docker/*.Dockerfile (scripts/validate_deploy.sh passes --config). Any finding
# of level info or above fails the check.
failure-threshold: info
ignored:
  # Pinning apt package versions: Debian and Ubuntu drop superseded versions from their archives, so exact
  # pins break rebuilds within weeks and block security updates. The base image tag (a build argument)
  # is the pin; the packages installed are only g++, tini, libgomp1 and ca-certificates.
  - DL3008
