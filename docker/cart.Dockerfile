# The slim cart-PC image: source, recorder (and, when they land, the observer). No torch.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml constraints.txt README.md ./
COPY bronchovo ./bronchovo
COPY shared ./shared
COPY services ./services
COPY sim ./sim
COPY evaluation ./evaluation
RUN pip install --no-cache-dir . -c constraints.txt
ENTRYPOINT ["python", "-m"]
