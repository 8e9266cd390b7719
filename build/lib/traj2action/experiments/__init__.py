"""The demo and the paper's experiment suites: resumable collect → train → evaluate pipelines."""
