"""The framework: stages and their parameters, frame grouping, the content-addressed cache, runs and pipelines."""
