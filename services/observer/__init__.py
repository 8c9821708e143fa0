"""The high-gain observer and its REST API (publishes `state`)."""
