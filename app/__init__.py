"""tetherlab application layer: web server, command-line interface and reports."""
