# One image for every ASMQ process; compose.yaml picks the subcommand.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /app
COPY pyproject.toml README.md ./
COPY asmq ./asmq
COPY schemas ./schemas
COPY services ./services
COPY deploy ./deploy
COPY recordings/sample.mcap ./recordings/sample.mcap
RUN pip install . && mkdir -p /app/recordings

VOLUME ["/app/recordings"]
EXPOSE 7447
ENTRYPOINT ["asmq"]
CMD ["--help"]
