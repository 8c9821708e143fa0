"""The high-gain observer and REST service (publishes `state`); lands with issue #5."""
