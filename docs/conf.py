"""
Sphinx configuration of the elirl_ros documentation site.

Markdown pages through myst-parser; the API reference from the numpydoc-style
docstrings through autodoc and napoleon. Built by ``make docs`` (into
``build/docs``) and by ``test/test_docs.py`` with warnings as errors.
"""

import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

project = 'elirl_ros'
author = 'elirl_ros contributors'
with open(os.path.join(ROOT, 'package.xml'), encoding='utf-8') as _f:
    release = version = re.search(r'<version>([^<]+)</version>', _f.read()).group(1)

extensions = [
    'myst_parser',
    'sphinx.ext.autodoc',
    'sphinx.ext.napoleon',
    'sphinx.ext.mathjax',
]
source_suffix = {'.md': 'markdown', '.rst': 'restructuredtext'}
root_doc = 'index'
exclude_patterns = ['_build']

myst_enable_extensions = ['dollarmath']
myst_heading_anchors = 4

autodoc_member_order = 'bysource'
autodoc_default_options = {'members': True}
napoleon_google_docstring = False
napoleon_numpy_docstring = True
# the type lines are prose ('ndarray of shape (d, k)'), not names to cross-reference
napoleon_use_param = False
napoleon_use_rtype = False
napoleon_use_ivar = True
# short names in the type lines ('d', 'alpha') name attributes of several classes
suppress_warnings = ['ref.python']

html_theme = 'alabaster'
html_title = 'elirl_ros'
