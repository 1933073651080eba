# One image for every lunaa service and the study server; the container's command picks which.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY services ./services
COPY storage ./storage
COPY web_tablet ./web_tablet
RUN pip install --no-cache-dir .
EXPOSE 8000
ENTRYPOINT ["lunaa"]
