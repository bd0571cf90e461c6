# The polishcell server with the simulated cell (CPU only).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 MUJOCO_GL=disable
WORKDIR /app

# torch first, from its CPU index: a plain `torch` requirement would pull a CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY app ./app
COPY bench ./bench
COPY controller ./controller
COPY models ./models
COPY sim ./sim
COPY frontend ./frontend
RUN pip install -e .

EXPOSE 8000
CMD ["polishcell", "serve"]
