"""bronchovo: vision-only bronchoscope navigation."""
