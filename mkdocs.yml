site_name: ldmg
site_description: Steer a pretrained diffusion policy toward goals and around semantic obstacles at inference time.
docs_dir: docs
site_dir: site
use_directory_urls: false  # plain .html files: the site opens from file:// as well
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  font: false  # no web fonts: nothing is fetched at run time
hooks:
  - docs/hooks/mkdocs_hooks.py
exclude_docs: |
  hooks/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: info
markdown_extensions:
  - admonition
  - pymdownx.details
  - pymdownx.superfences
  - tables
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            show_source: false
            docstring_style: sphinx
            show_root_heading: true
            members_order: source
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - The rules: concepts/rules.md
      - Scorers: concepts/scorers.md
      - The sampler: concepts/sampler.md
  - Guides:
      - Steer your own policy: guides/steer.md
      - LeRobot: guides/lerobot.md
      - Scorers (latent, oracle): latent.md
      - Sensitivity studies: sensitivity.md
      - CubeTouch: cubes.md
      - Training the models: training.md
      - Figures: figures.md
      - CALVIN: calvin.md
      - Scale-out with Ray: ray.md
      - Options from typed configs: cli.md
  - Reference:
      - CLI: reference/cli.md
      - Library API: reference/api.md
      - Harness API: reference/harness.md
      - Integrations API: reference/integrations.md
  - Report:
      - Verdict: report/index.md
      - Table I: report/table1.md
      - Ablation: report/ablation.md
      - Scale sweep: report/scale.md
      - Latent study: report/latent.md
      - Oracle and sensitivity: report/oracle.md
      - Baselines: report/baselines.md
      - CALVIN: report/calvin.md
      - LeRobot: report/lerobot.md
      - Speed: report/speed.md
      - Provenance: report/provenance.md
      - Measurement log: log.md
