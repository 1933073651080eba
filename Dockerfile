# One image for every lunaa service; the container's command picks the service.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY services ./services
COPY storage ./storage
RUN pip install --no-cache-dir .
ENTRYPOINT ["lunaa"]
