"""Built-in plant models of qfi_opt (installed as the subpackage ``qfi_opt.models``).

Each module follows the model contract of :mod:`qfi_opt.symbolic`; a model file a user writes in
the same form can be passed by path wherever a built-in name is accepted.
"""
