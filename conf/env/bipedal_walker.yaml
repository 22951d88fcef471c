# BipedalWalker-v3: the schema's default env id (tatd3/config.py, EnvConfig), so this file
# only names the group choice.
