"""``python -m csrl_envs``: print the table of the bundled environments, or rewrite the README's
(``--write-readme``) from the registry (:mod:`csrl_envs.registry`)."""

from .registry import main

main()
