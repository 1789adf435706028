"""``python -m mk3s_gym.references``: make the packaged reference scores (:func:`mk3s_gym.reference.main`)."""

import sys

from mk3s_gym.reference import main

sys.exit(main())
