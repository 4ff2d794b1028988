site_name: flock_envs
site_description: G-flocking, a fast batched swarm simulator with Gymnasium and PettingZoo faces, and tuners for its 20 rule weights
docs_dir: docs
strict: true
# The build hook below is code, not a page.
exclude_docs: |
  hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# Links and anchors between pages are checked: with `mkdocs build --strict` a broken one fails.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

# The figures live once, in scripts/results/ (the scripts write them there); this hook serves them
# to the site as img/NAME, so the pages and `mkdocs build --strict` find them without a copy.
hooks:
  - docs/hooks/mkdocs_hooks.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # The code documents related parameters together ("a, b: ..."), which griffe reads as
            # one unknown name; and many parameters are typed in the signature only.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Using it: usage.md
  - Model: model.md
  - Scenarios: scenarios.md
  - Platforms and realism: platforms-and-realism.md
  - Platforms: platforms.md
  - Rule models: rule-models.md
  - MuJoCo transfer: transfer.md
  - Tuning: tuning.md
  - Tuners: tuners.md
  - Results: results.md
  - Performance: performance.md
  - Speed profile: performance-profile.md
  - Extending: extending.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - Parameters: api/params.md
      - Rule models, platforms, conditions: api/models.md
      - Scenarios: api/scenarios.md
      - Metrics: api/metrics.md
      - Environments: api/envs.md
      - Optimizers: api/optimizers.md
