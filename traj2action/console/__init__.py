"""The web console: record, evaluate trial by trial, and view datasets in a browser (docs/console.md)."""
