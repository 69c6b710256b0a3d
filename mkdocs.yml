# The documentation site: MkDocs with the Material theme, the API reference by mkdocstrings from the
# docstrings, the CLI reference from the commands' own --help (docs/_hooks/cli_reference.py).
# `make docs` builds it into site/ with --strict (every warning, a broken link included, fails the build).
site_name: wme
site_description: Weighted model estimation for offline model-based reinforcement learning, in JAX
docs_dir: docs
site_dir: site
exclude_docs: |
  _hooks/
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    primary: indigo
hooks:
  - docs/_hooks/cli_reference.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            extensions:
              - docs/_hooks/sphinx_roles.py:SphinxRoles
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_if_no_docstring: false
            filters: ["!^_"]
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started:
      - Install: install.md
      - Quickstart: quickstart.md
      - Your data: your_data.md
  - Jobs:
      - Evaluating a policy: evaluating.md
      - Learning a policy: learning.md
      - Choosing a policy: selection.md
      - Datasets: datasets.md
      - Beside other offline RL libraries: peers.md
  - Background:
      - The method: method.md
      - The choices: choices.md
      - Architecture: architecture.md
      - Run directories: run_directories.md
      - Performance: performance.md
  - Results:
      - Current results: results.md
      - Experiment log: experiments.md
  - Reference:
      - Command line: reference/cli.md
      - Command-line conventions: cli.md
      - "wme (top level)": api/wme.md
      - wme.data: api/data.md
      - wme.models: api/models.md
      - wme.ratio: api/ratio.md
      - wme.rollout: api/rollout.md
      - wme.algorithms: api/algorithms.md
      - wme.agents.sac: api/sac.md
      - wme.envs: api/envs.md
      - wme.datasets: api/datasets.md
      - wme.eval: api/eval.md
  - Changelog: changelog.md
