"""Work that runs in child processes, never in the server's: training and use-case reports."""
