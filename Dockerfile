# The polishcell server with the simulated cell (CPU only). Not built here: no Docker engine runs
# on the machines this project is developed and tested on (see README, "Installs").
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 MUJOCO_GL=disable
WORKDIR /app

# Everything from the lock, as `make install` does, resolving nothing: torch's +cpu build comes
# from PyTorch's CPU index (PyPI has no +cpu builds), every other pin from PyPI.
COPY requirements.lock ./
RUN pip install --no-deps -r requirements.lock --extra-index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY app ./app
COPY bench ./bench
COPY controller ./controller
COPY models ./models
COPY sim ./sim
COPY frontend ./frontend
RUN pip install --no-deps --no-build-isolation -e . && pip check

EXPOSE 8000
CMD ["polishcell", "serve"]
