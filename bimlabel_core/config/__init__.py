"""The site file as typed, validated, frozen settings."""
