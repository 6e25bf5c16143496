# One image for every ADP service (actor, learner, discriminator, dataset); compose picks the role by command.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    MUJOCO_GL=disable MPLBACKEND=Agg

WORKDIR /app
# CPU wheel of torch first: an unpinned torch would pull a multi-GB CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY cli ./cli
RUN pip install .

RUN useradd --create-home --uid 1000 adp && mkdir -p /data/datasets /data/runs && chown -R adp /data
USER adp
VOLUME ["/data/datasets", "/data/runs"]
ENTRYPOINT ["adp"]
CMD ["--help"]
