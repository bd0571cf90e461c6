# The server with the simulated cell, on PostgreSQL instead of the default SQLite file.
#   docker compose up --build
# then create a key: docker compose exec cell polishcell keys create --role admin
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: polishcell
      POSTGRES_PASSWORD: polishcell
      POSTGRES_DB: polishcell
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U polishcell -d polishcell"]
      interval: 2s
      timeout: 3s
      retries: 30

  cell:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      POLISHCELL_DATABASE_URL: postgresql+psycopg://polishcell:polishcell@db:5432/polishcell
      POLISHCELL_HOST: 0.0.0.0
      POLISHCELL_DATA_DIR: /data
    volumes:
      - celldata:/data
    ports:
      - "8000:8000"   # dashboard, REST API (/docs), websockets, the 3D view (/viewer/)

volumes:
  pgdata:
  celldata:
