# One image for every InTAP service; compose.yaml picks the service by its command.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 MUJOCO_GL=egl
WORKDIR /opt/intap
COPY requirements.lock pyproject.toml README.md ./
RUN pip install --no-cache-dir -r requirements.lock
COPY shared ./shared
COPY services ./services
COPY lab ./lab
COPY cli ./cli
COPY deploy ./deploy
RUN pip install --no-cache-dir --no-deps .
ENTRYPOINT ["intap"]
