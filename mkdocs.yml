site_name: infuser
site_description: Hybrid continuous-time robot policies with multi-rate sensor fusion
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            heading_level: 3
            docstring_style: google
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
nav:
  - Getting started: index.md
  - Concepts: concepts.md
  - Training and presets: training.md
  - Reproducing the paper: paper.md
  - Datasets and LeRobot: datasets.md
  - Environments: environments.md
  - Scaling out: scaling.md
  - Deployment: deployment.md
  - Diagnostics: diagnostics.md
  - Where things live: layout.md
  - API reference: api.md
