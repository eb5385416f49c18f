# The documentation site: `make docs` builds it (strict) into site/, `make docs-serve` serves it.
site_name: cps_bench
site_description: Benchmark of model-free RL controllers (RL-PID, RL-MPC) for cyber-physical systems under attack
docs_dir: docs
site_dir: site
strict: true
hooks:
  - mkdocs_hooks.py
watch:  # make docs-serve rebuilds on a change of these too (README page, docstrings)
  - README.md
  - mkdocs_hooks.py
  - cps_bench

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - mdx_truly_sane_lists:  # the pages nest lists by 2 spaces, as a forge renders them
      nested_indent: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search:
      # the search index of every page; tests/test_docs.py builds without it (DOCS_SEARCH=false:
      # a third of the build's time, and it writes no warning)
      enabled: !ENV [DOCS_SEARCH, true]
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings document some parameters by name only (their types are in
              # the signature or obvious) and group others ("low, high: the bounds"), which
              # the Google parser reads as one unknown name
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - README: readme.md
  - Concepts:
      - Overview: concepts.md
      - The model: model.md
      - Learning: learning.md
      - Observations and the oracle: observations.md
      - Attacks: attacks.md
      - Robustness curves: robustness.md
      - Plants: plants.md
  - How-to:
      - Overview: howto.md
      - Usage: usage.md
      - Extending: extending.md
      - The gymnasium adapter: gym.md
      - Faults: faults.md
  - Results:
      - results.md
      - The paper study:
          - paper_sweep/index.md
          - paper_sweep/kpis.md
          - paper_sweep/claims.md
      - The paper study, 3 seeds of the fixed controllers:
          - paper_sweep_fixed_3seeds/index.md
          - paper_sweep_fixed_3seeds/kpis.md
      - The paper-literal task:
          - paper_literal/index.md
          - paper_literal/kpis.md
          - paper_literal/claims.md
      - The clock canary on the paper-literal task:
          - paper_literal_canary/index.md
          - paper_literal_canary/kpis.md
      - The second-order plant:
          - plant_second_order/index.md
          - plant_second_order/kpis.md
          - plant_second_order/claims.md
      - The tank:
          - plant_tank/index.md
          - plant_tank/kpis.md
          - plant_tank/claims.md
      - The detectors:
          - resilient/index.md
          - resilient/kpis.md
          - resilient/claims.md
  - Benchmarks:
      - benchmarks.md
      - history.md
  - Testing:
      - testing.md
      - mutation.md
  - API reference:
      - api/index.md
      - api/config.md
      - api/envs.md
      - api/controllers.md
      - api/agents.md
      - api/evaluation.md
      - api/runs.md
      - api/report.md
