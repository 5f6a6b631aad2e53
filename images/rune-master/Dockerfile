# The RUNE-like master: REST control API, step barrier, ΔQ push into the robots' namespaces.
# It is the one container that needs the Docker socket and CAP_NET_ADMIN (see README).
ARG APP_IMAGE
FROM ${APP_IMAGE}
EXPOSE 8470
ENTRYPOINT ["/opt/rune/bin/rune"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8470"]
