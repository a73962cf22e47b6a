"""dmarl.learning"""
