"""``python -m gradcurriculum.cli``, the same as the ``gradcurriculum`` console script."""

from gradcurriculum.cli import main

main()
