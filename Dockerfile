# The assistlab image: the app, the migration job and the trainer all run it
# (docker-compose.yml). Dependencies come from the runtime lock file, the versions the
# test suite ran against (requirements/README.md says how to update it).
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# an unprivileged user owns nothing but its home; the code stays root's, read-only to it
RUN groupadd --system assistlab && useradd --system --gid assistlab --create-home assistlab

WORKDIR /app
COPY requirements/build.lock requirements/runtime.lock requirements/
RUN pip install --require-hashes -r requirements/build.lock \
    && pip install --require-hashes -r requirements/runtime.lock

# the package is installed in place (editable, no dependencies: the lock has them),
# since the server finds migrations/, templates/ and static/ next to server/; built with
# the pinned setuptools of build.lock rather than whatever an isolated build would fetch
COPY pyproject.toml README.md ./
COPY server server
COPY migrations migrations
COPY templates templates
COPY static static
RUN pip install --no-deps -e . --no-build-isolation && assistlab --help > /dev/null

USER assistlab
WORKDIR /home/assistlab
EXPOSE 8000
# docker-compose.yml sets the command of each service; alone, the image serves the
# bundled demo study on an SQLite file in the container (for a smoke test only)
CMD ["assistlab", "serve", "--host", "0.0.0.0"]
