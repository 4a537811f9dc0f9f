site_name: avss_jax
site_description: >-
  The nonlinear servo-hydraulic quarter-car active suspension of Pedro & Dahunsi (2011) in JAX:
  simulate, identify, control, sweep and retune.
docs_dir: docs
site_dir: site
exclude_docs: |
  *.py
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - toc.follow
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 3
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model.md
  - Controllers: controllers.md
  - Identification: identification.md
  - Sweeps: sweeps.md
  - Tuning: tuning.md
  - Comfort: comfort.md
  - Performance: performance.md
  - Reproducing the paper: reproducing.md
  - Reference:
      - CLI: reference/cli.md
      - Config: reference/config.md
      - API: reference/api.md
