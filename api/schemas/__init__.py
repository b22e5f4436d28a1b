"""Request and response models, one family (Create / Public / List) per resource."""
